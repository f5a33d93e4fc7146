#!/usr/bin/env python3
"""Study: --demodulate remodulated by the denoised albedo instead of the frame's own noisy one.

    python scripts/remodulation_study.py --shots dynamic_light fast_object

--demodulate divides colour by the frame's 16-spp albedo and multiplies the result by the same
albedo, so the albedo's own noise goes back into the output unfiltered. This study rebuilds what
remodulating by a denoised albedo would give, without changing the pipeline: the demodulated
run's output divided by the factor it was multiplied by (quieten.guides.demodulation_factor of
the noisy albedo) and multiplied by the factor of the albedo pass denoised by the pipeline itself
(the albedo as the denoised pass, the shot's other settings unchanged; --albedo-stage3: stages
1-3 only). Prints relMSE and flicker
(scripts/harness.py's score) of the defaults, --demodulate and the rebuilt variant, and OIDN's.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np

from harness import read_layer, score, shot_by_key  # scripts/ is on sys.path
from quality import run_oidn, run_pipeline


def rebuilt(shot, demod: dict, albedo_denoised: dict) -> dict:
    """frame -> the demodulated result remodulated by the denoised albedo's factor."""
    from quieten.frames import FramePattern
    from quieten.guides import demodulation_factor
    pat = FramePattern(shot.input)
    out = {}
    for t in shot.frames:
        noisy_f = demodulation_factor(read_layer(pat.path(t), shot.albedo)).astype(np.float64)
        clean_f = demodulation_factor(albedo_denoised[t]).astype(np.float64)
        out[t] = demod[t] / noisy_f * clean_f
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shots", nargs="+", default=["dynamic_light", "fast_object"])
    ap.add_argument("--albedo-stage3", action="store_true",
                    help="denoise the albedo with stages 1-3 only (stage 4 blurs its texture)")
    a = ap.parse_args(argv)
    from quieten.device import Device
    device = Device()
    work = Path(tempfile.mkdtemp(prefix="quieten-remod-"))
    for key in a.shots:
        shot = shot_by_key(key, work)
        d = work / shot.name
        res = {"defaults": run_pipeline(shot, device, d, "defaults", lambda s: s)[0],
               "demod": run_pipeline(shot, device, d, "demod", lambda s: dataclasses.replace(
                   s, demodulate=shot.albedo))[0]}
        alb_shot = dataclasses.replace(shot, layer=shot.albedo)   # read the albedo back
        albedo = run_pipeline(alb_shot, device, d, "albedo", lambda s: dataclasses.replace(
            s, passes=[shot.albedo], spatial=not a.albedo_stage3))[0]
        res["demod, denoised albedo"] = rebuilt(shot, res["demod"], albedo)
        res["oidn"] = run_oidn(shot, d / "oidn")[0]
        scores = {m: score(shot, imgs, with_flip=False) for m, imgs in res.items()}
        o = scores["oidn"]
        print(f"== {shot.name}")
        for m, s in scores.items():
            print(f"  {m:24s} relMSE {s['relmse']:.5f} ({s['relmse'] / o['relmse']:.2f}x OIDN) "
                  f"flicker {s['flicker']:.5f} ({s['flicker'] / o['flicker']:.2f}x)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
