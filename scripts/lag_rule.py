#!/usr/bin/env python3
"""An oracle for a finish-side lag rule (docs/hard_shots.md, fog): ``--finish oidn``'s frames
mixed with OIDN on the raw frame where their LOW x LOW box means differ by more than RHO of the
raw one's (share of OIDN clip((r - RHO) / RHO, 0, 1)), scored as x OIDN per frame. A bound on a
rule, not a method: it reads the peer's output.

    QUIETEN_CORPUS=/work/corpus python scripts/lag_rule.py fog refraction thin_fence \\
        light_change dof motion_blur fast_object dynamic_light

motion_blur runs with --zero-motion camera (its Vector pass is zero: refused otherwise).
"""
from __future__ import annotations

import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np

from harness import score, shot_by_key      # scripts/ is on sys.path
from light_lag import box
from quality import run_oidn, run_pipeline

RHOS = (0.01, 0.02, 0.04)   # relative box-mean differences above which OIDN's share grows
FLOOR = 1e-3                # added to the raw box mean (black pixels)


def mixed(fin: dict, raw: dict, rho: float) -> dict:
    """Frame -> the finish mixed with the raw frame's OIDN by the rule."""
    out = {}
    for t in fin:
        r = np.abs(box(fin[t] - raw[t]).mean(0)) / (np.abs(box(raw[t]).mean(0)) + FLOOR)
        w = np.clip((r - rho) / rho, 0.0, 1.0)[None]
        out[t] = (1 - w) * fin[t] + w * raw[t]
    return out


def main(argv=None) -> int:
    from quieten.device import Device
    device = Device()
    for key in (argv if argv is not None else sys.argv[1:]):
        with tempfile.TemporaryDirectory() as tmp:
            work = Path(tmp)
            shot = shot_by_key(key, work)
            extra = {"zero_motion": "camera"} if key == "motion_blur" else {}
            fin = run_pipeline(shot, device, work, "finish", lambda s: dataclasses.replace(
                s, finish="oidn", **extra))[0]
            raw = run_oidn(shot, work / "oidn")[0]
        base = score(shot, raw, with_flip=False)
        row = [key]
        for rho in (None,) + RHOS:
            sc = score(shot, fin if rho is None else mixed(fin, raw, rho), with_flip=False)
            row.append(f"{'finish' if rho is None else rho}: {sc['relmse'] / base['relmse']:.3f}x"
                       f" / {sc['flicker'] / base['flicker']:.3f}x")
        print(" | ".join(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
