#!/usr/bin/env python3
"""A copy of a Cycles shot whose Vector pass is estimated from the cameras fitted to each frame's
Position pass alone (quieten.camera), for measuring what such vectors would give where the
renderer wrote none (motion blur on: the Vector pass is all zero, docs/hard_shots.md).

    python scripts/camera_vectors.py /work/corpus/cycles/motion_blur /tmp/mbcam/cycles/motion_blur
    QUIETEN_CORPUS=/tmp/mbcam python scripts/regions.py --shots motion_blur --methods defaults

Frame t's camera P_t: every geometry pixel's Position projects to its own pixel centre. Every
geometry pixel is taken as static, x_{t+-1} = P_{t+-1} X (a moving object gets its place as if it
stood still: the Pref identifier rejects what is found there), the background moves by
M_{t+-1} M_t^-1. A frame whose fit or whose neighbour's fit is poor keeps 0 (unknown) in that
direction. The other folders (reference, truth, ...) are linked, not copied. Prints per frame
the fit and, where the shot has truth/, the estimate's error against the true backward vectors
on the pixels whose object does not move (median and 95th percentile, px).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from quieten import camera, exr, motion

POSITION = "ViewLayer.Position"
VECTOR = "ViewLayer.Vector"


def truth_error(truth: Path, estimate: np.ndarray, ids: np.ndarray, moving: set) -> str:
    """The estimate's backward error against the truth file's, on valid static pixels."""
    t = exr.read_exr(truth)
    if "backward" not in t.layers():
        return "no truth"
    true = t.get_pass("backward")[:2]   # X, Y and backward.valid (render_kit.py's truth)
    part, _ = t.locate("backward")
    valid = t.get_channels(["backward.valid"], part.index)[0]
    ok = np.isfinite(true).all(axis=0) & ~np.isin(np.round(ids), list(moving)) & (valid > 0.5)
    err = np.hypot(*(estimate - true))[ok]
    return f"static error median {np.median(err):.3f} px, p95 {np.percentile(err, 95):.3f} px"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("shot", type=Path, help="a corpus shot folder (noisy_016spp, reference, ...)")
    ap.add_argument("out", type=Path, help="the copy's shot folder")
    ap.add_argument("--moving", type=float, nargs="*", default=[],
                    help="Object Index values of moving objects (left out of the truth error)")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    for entry in a.shot.iterdir():
        if not entry.name.startswith("noisy") and not (a.out / entry.name).exists():
            os.symlink(entry.resolve(), a.out / entry.name)
    for noisy in sorted(a.shot.glob("noisy_*")):
        frames = sorted(noisy.glob("*.exr"))
        images = [exr.read_exr(f) for f in frames]
        cams = [camera.fit_now(im.get_pass(POSITION)) for im in images]
        cams = [c if c is not None and c.problem() is None else None for c in cams]
        (a.out / noisy.name).mkdir(exist_ok=True)
        for i, (f, im, cam) in enumerate(zip(frames, images, cams)):
            pos = im.get_pass(POSITION)
            prev = cams[i - 1] if i > 0 else None
            nxt = cams[i + 1] if i + 1 < len(cams) else None
            if cam is None:
                prev = nxt = None
                cam = camera.Projection(np.eye(3, 4), 0.0, 0.0, 0.0)
            bwd, fwd = (camera.estimated_vectors(pos, cam, other)[0] for other in (prev, nxt))
            part, names = im.locate(VECTOR)
            im.set_channels(names, motion.from_internal("cycles", fwd, bwd), part.index)
            exr.write_exr_atomic(im, a.out / noisy.name / f.name)
            truth = a.shot / "truth" / f.name
            extra = truth_error(truth, bwd, im.get_pass("ViewLayer.Object Index")[0],
                                set(a.moving)) if truth.exists() and prev is not None else ""
            print(f"{f.name}: camera {cam.error:.3f} px ({100 * cam.inliers:.0f} % inliers)"
                  if cams[i] is not None else f"{f.name}: no camera", extra, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
