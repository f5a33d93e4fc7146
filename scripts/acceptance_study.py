"""Acceptance (stage 2b) measurements: the Cycles shots and the synthetic light switch.

    python scripts/acceptance_study.py cycles SHOT OUT_PATTERN   # relMSE / flicker, frames 3-12
    python scripts/acceptance_study.py switch [--accept on|off] [--blur-mode M] [--no-spatial]

cycles: evaluates a `quieten denoise` output (OUT_PATTERN, e.g. /tmp/o/o.####.exr) against the
shot's two reference groups (two-group relMSE, flicker as ../shared/data/cycles/README.md defines).
switch: writes quieten.synthetic.make_shot(96, 64, 12, camera='pan', light='switch') with the
Cycles layout, denoises it, and prints the relMSE per frame against the clean frames, the switch
frame's error over the median of the frames at least r away from the switch (the "no ghosts"
ratio, must be <= 2).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from quieten import exr, metrics
from quieten.frames import FramePattern

CYC = Path("/work/shared/data/cycles")
if not CYC.is_dir():
    CYC = Path(__file__).resolve().parents[2] / "shared" / "data" / "cycles"


def _rgb(pattern, f, layer="ViewLayer.Combined"):
    return exr.read_exr(FramePattern(str(pattern)).path(f)).get_pass(layer)[:3]


def cycles(shot: str, out: str, frames=range(3, 13)):
    D = CYC / shot
    # two groups as the shots' README defines: a|b, or a+b|c+d for four parts
    parts = sorted(p.name for p in (D / "reference").iterdir() if p.is_dir())
    half = len(parts) // 2
    group = lambda ps, f: np.mean([_rgb(D / "reference" / p / f"{shot}.####.exr", f)
                                   for p in ps], axis=0)
    A = [group(parts[:half], f) for f in frames]
    B = [group(parts[half:], f) for f in frames]
    tr = [exr.read_exr(FramePattern(str(D / "truth" / f"{shot}.####.exr")).path(f)) for f in frames]
    bw = [t.get_pass("backward") for t in tr]
    bv = [(t.get_pass("backward.valid")[0] > 0.5).astype(np.uint8) for t in tr]
    rows = {}
    for name, pat in (("noisy", D / "noisy_016spp" / f"{shot}.####.exr"), ("out", out)):
        X = [_rgb(pat, f) for f in frames]
        rel = float(np.mean([metrics.relmse_unbiased(x, a, b) for x, a, b in zip(X, A, B)]))
        fl = float(metrics.flicker(X, A, bw, bv, reference_b=B))
        rows[name] = (rel, fl)
        print(f"{shot} {name}: relMSE {rel:.5f} flicker {fl:.5f}")
    return rows


def switch(extra: list[str], radius=2, seed=3):
    from quieten.cli import main
    from quieten.synthetic import make_shot
    n, light_frame = 12, 6
    shot = make_shot(96, 64, n, camera="pan", light="switch", light_frame=light_frame, seed=seed)
    with tempfile.TemporaryDirectory() as tmp:
        paths = shot.write(tmp, layout="cycles")
        out = Path(tmp) / "out" / "o.####.exr"
        args = ["denoise", str(paths["noisy"]), "-o", str(out), "--pass", "ViewLayer.Combined",
                "--id", "ViewLayer.Pref", "--motion", "ViewLayer.Vector",
                "--motion-convention", "cycles", "--radius", str(radius)] + extra
        rc = main(args)
        if rc:
            sys.exit(rc)
        errs, noisy = [], []
        for i in range(n):
            f = shot.first_frame + i
            x = _rgb(out, f)
            ref = shot.clean[i].astype(np.float64)
            errs.append(float(metrics.relmse(x, ref)))
            noisy.append(float(metrics.relmse(shot.noisy[i], ref)))
    sw = light_frame  # index of the first frame with the new light (light_scale(t), t from 0)
    steady = [e for i, e in enumerate(errs) if abs(i - sw) > radius and radius <= i < n - radius]
    base = float(np.median(steady))
    for i, (e, z) in enumerate(zip(errs, noisy)):
        tag = " <- switch" if i == sw else ""
        print(f"frame {shot.first_frame + i:2d}: relMSE {e:.5f} (noisy {z:.5f}){tag}")
    worst = max(errs[sw - 1], errs[sw])
    print(f"switch frames {worst:.5f} / steady median {base:.5f} = {worst / base:.2f} (<= 2: no ghost)")
    return worst / base


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=("cycles", "switch"))
    ap.add_argument("rest", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    if a.what == "cycles":
        cycles(a.rest[0], a.rest[1])
    else:
        switch(a.rest)
