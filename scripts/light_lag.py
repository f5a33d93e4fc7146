#!/usr/bin/env python3
"""Why the blend loses on one region: the temporal lag a light change leaves there, and whether
stage 2b's light test could see it, per stage-2b confidence group (docs/hard_shots.md, fog).

    QUIETEN_CORPUS=/work/corpus python scripts/light_lag.py fog --region 0 \\
        --variant inv:zero_motion=invalid

Runs ``--finish oidn`` (with its confidence), ``--no-spatial`` (the blend alone), each
``--variant`` under ``--finish oidn``, and OIDN per frame; then over the region's pixels (the
noisy frame's Object Index), split by the defaults' effective sample count c (< 3: the finish
mixes OIDN on the raw frame in), prints per method the two-group relMSE and its low-frequency
part (the LOW x LOW box mean of x - reference, squared, over reference^2 + 0.01: a bias, which
no finish removes), and from the references: the true change of the box mean from frame t-1 to t
(median and 90th percentile, relative) and the light test's statistic for it, z^2 = n m^2 / v
with m that change and v twice the raw frame's noise variance over the box (stage 2b rejects
above KAPPA^2 = 9).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np

from harness import shot_by_key      # scripts/ is on sys.path
from quality import run_oidn, run_pipeline
from regions import confidence, parse_variant
from quieten.method import BOX       # stage 2b's light-test box radius

LOW = 2 * BOX + 1   # px: the box of the low-frequency error and of the light test
EPS = 1e-2       # relMSE's denominator offset (quieten.metrics)
GROUPS = (("c >= 3", lambda c: c >= 3), ("c < 3", lambda c: c < 3))


def box(x: np.ndarray, k: int = LOW) -> np.ndarray:
    """The k x k box mean of each plane of x (C, H, W), edges replicated."""
    r = k // 2
    p = np.pad(x, ((0, 0), (r, r), (r, r)), mode="edge")
    c = np.pad(np.cumsum(np.cumsum(p, 1), 2), ((0, 0), (1, 0), (1, 0)))
    h, w = x.shape[1:]
    return (c[:, k:k + h, k:k + w] - c[:, :h, k:k + w] - c[:, k:k + h, :w] + c[:, :h, :w]) / k ** 2


def frame_region(shot, t: int, ident: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame t's region mask (H, W) and its noisy beauty (3, H, W) float64."""
    from quieten import exr
    from quieten.frames import FramePattern
    img = exr.read_exr(FramePattern(shot.input).path(t))
    return np.rint(img.get_pass("ViewLayer.Object Index")[0]) == ident, \
        img.get_pass(shot.layer)[:3].astype(np.float64)


def errors(shot, images: dict, conf: dict, ident: int) -> dict:
    """{group: {method: [relMSE, low-frequency part]}, plus 'change' and 'z2' lists}."""
    out = {g: {"px": 0, "methods": {m: [0.0, 0.0] for m in images}, "change": [], "z2": []}
           for g, _ in GROUPS}
    for t in shot.frames:
        mask, noisy = frame_region(shot, t, ident)
        a, b = shot.ref_a[t], shot.ref_b[t]
        ref = 0.5 * (a + b)
        den = ref.mean(0) ** 2 + EPS
        per = {m: (((x[t] - a) * (x[t] - b)).mean(0) / den, (box(x[t] - ref) ** 2).mean(0) / den)
               for m, x in images.items()}
        change = z2 = None
        if t - 1 in shot.ref_a:
            y, y0 = ref.mean(0), (0.5 * (shot.ref_a[t - 1] + shot.ref_b[t - 1])).mean(0)
            m = box((y - y0)[None])[0]
            change = np.abs(m) / np.maximum(box(y[None])[0], 1e-12)
            z2 = LOW ** 2 * m * m / np.maximum(2 * box(((noisy.mean(0) - y) ** 2)[None])[0], 1e-30)
        for g, pick in GROUPS:
            sel = mask & pick(conf[t])
            out[g]["px"] += int(sel.sum())
            for name, (rel, low) in per.items():
                out[g]["methods"][name][0] += float(rel[sel].sum())
                out[g]["methods"][name][1] += float(low[sel].sum())
            if change is not None:
                out[g]["change"].append(change[sel])
                out[g]["z2"].append(z2[sel])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("shot")
    ap.add_argument("--region", type=int, default=0, help="Object Index of the region")
    ap.add_argument("--variant", action="append", type=parse_variant, default=[])
    a = ap.parse_args(argv)
    from quieten.device import Device
    device = Device()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        shot = shot_by_key(a.shot, work)
        runs = {"finish": {"finish": "oidn", "confidence_aov": True}, "blend": {"spatial": False}}
        runs |= {name: {"finish": "oidn"} | f for name, f in a.variant}
        images = {name: run_pipeline(shot, device, work, name,
                                     lambda s, f=f: dataclasses.replace(s, **f))[0]
                  for name, f in runs.items()}
        images["oidn"] = run_oidn(shot, work / "oidn")[0]
        res = errors(shot, images, confidence(shot, work / "finish"), a.region)
    print(f"{a.shot}, Object Index {a.region}, frames {shot.frames[0]}-{shot.frames[-1]}")
    for g, r in res.items():
        px = max(r["px"], 1)
        ch, z2 = np.concatenate(r["change"]), np.concatenate(r["z2"])
        print(f"  {g}: {r['px'] / len(shot.frames):.0f} px a frame; box change per frame median "
              f"{np.median(ch):.3f}, p90 {np.percentile(ch, 90):.3f}; light test z^2 median "
              f"{np.median(z2):.2f}, {100 * (z2 > 9).mean():.0f} % above 9")
        for name, (rel, low) in r["methods"].items():
            print(f"    {name:8s} relMSE {rel / px:.3g}  low-frequency {low / px:.3g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
